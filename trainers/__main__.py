"""``python -m trainers`` == ``torchship-train``."""

from trainers.cli import main

raise SystemExit(main())
