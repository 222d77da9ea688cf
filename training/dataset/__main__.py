"""``python -m training.dataset``: the same as ``latentpilot-gen-dataset``."""

import sys

from training.dataset.runner import main

if __name__ == "__main__":
    sys.exit(main())
