from tiltswarm.cli import main

raise SystemExit(main())
