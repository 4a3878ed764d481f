"""`python -m companion` is the `iapf` command."""

from companion.cli import main

raise SystemExit(main())
