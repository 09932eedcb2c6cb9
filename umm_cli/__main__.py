"""`python -m umm_cli` is `umm`."""

from umm_cli.main import main

raise SystemExit(main())
