"""``python -m flowtrack`` runs the command-line tool."""

from flowtrack.cli import main

raise SystemExit(main())
