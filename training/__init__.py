"""Training side of pnpgap (torch): models, losses, datasets, trainer, evaluation."""
