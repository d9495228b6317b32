from infuser.cli import main

main()
