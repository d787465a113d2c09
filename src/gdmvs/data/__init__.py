"""Training and evaluation data: procedural synthetic scenes and dataset readers."""
