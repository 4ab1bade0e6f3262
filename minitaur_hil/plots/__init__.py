"""Figures of training runs and episodes for ``minitaur-hil plot`` (matplotlib, headless: PNG and SVG)."""
