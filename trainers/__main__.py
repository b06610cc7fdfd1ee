"""``python -m trainers`` == ``torchship-train``."""

from trainers.cli import console

console()
