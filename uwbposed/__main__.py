from uwbposed.cli import main

raise SystemExit(main())
