"""`python -m scflow2_training.evaluate`: validate checkpoints on held-out meshes (`loop/evaluate.py`)."""

from .loop.evaluate import main

if __name__ == "__main__":
    main()
