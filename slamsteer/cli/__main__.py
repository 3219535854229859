"""``python -m slamsteer.cli`` (also what ``torchrun ... -m slamsteer.cli train`` runs)."""

from slamsteer.cli import main

main()
