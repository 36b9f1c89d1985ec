from softnerf.cli import main

main()
