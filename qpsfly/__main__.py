from qpsfly.app.cli import main

raise SystemExit(main())
