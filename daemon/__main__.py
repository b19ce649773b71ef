"""``python -m visemespace.daemon`` is the ``visemespace`` command."""

from .cli import main

raise SystemExit(main())
