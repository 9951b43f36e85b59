from canloop.cli import main

raise SystemExit(main())
