"""`python -m scflow2_training.train`: the training command (the loop lives in `loop/train.py`)."""

from .loop.train import main

if __name__ == "__main__":
    main()
