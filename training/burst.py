"""`python -m scflow2_training.burst`: the kit for training on an offline machine (`offline/kit.py`)."""

from .offline.kit import main

if __name__ == "__main__":
    main()
