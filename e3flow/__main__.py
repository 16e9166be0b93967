from e3flow.cli import main

raise SystemExit(main())
