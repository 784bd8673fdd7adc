from crhil.cli import main

raise SystemExit(main())
