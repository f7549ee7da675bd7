"""``python -m distill.experiment``: the miniature pipeline's command line."""
from distill.experiment.pipeline import main

if __name__ == "__main__":
    main()
