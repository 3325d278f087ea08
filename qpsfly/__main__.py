from qpsfly.cli import main

raise SystemExit(main())
