"""`python -m server.cli`: as `rcm-console`."""

from server.cli import main

raise SystemExit(main())
