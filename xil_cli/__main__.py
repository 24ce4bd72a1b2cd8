from xil_cli.main import main

raise SystemExit(main())
