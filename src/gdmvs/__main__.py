"""``python -m gdmvs`` runs the ``gdmvs`` command (also under ``torchrun -m gdmvs``)."""

import sys

from gdmvs.cli import main

sys.exit(main())
