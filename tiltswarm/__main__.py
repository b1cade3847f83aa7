"""``python -m tiltswarm``: the ``tiltswarm`` console script (an entry point nothing imports)."""

from ground_station.cli import main

raise SystemExit(main())
