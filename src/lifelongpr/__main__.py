"""``python -m lifelongpr``: the console script, so that ``torchrun --nproc-per-node=N -m lifelongpr
run ...`` starts data-parallel training (torchrun runs a module, not a console script)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
