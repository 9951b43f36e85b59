from canloop.cli.app import main

raise SystemExit(main())
