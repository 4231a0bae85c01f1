from vibctl.launch import main

main()
