"""SAC learner: config, agent, replay, checkpoints, policy export and the torch-free numpy policy.

Import the submodules directly; this package imports nothing so that ``rl.numpy_policy`` and ``rl.replay``
stay usable on the robot without torch.
"""
