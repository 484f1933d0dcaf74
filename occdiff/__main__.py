from occdiff.cli import main

raise SystemExit(main())
