from minitaur_hil.cli.main import main

main()
