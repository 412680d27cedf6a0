"""Regenerate the shipped model meshes: `python -m jaxflip.data [--out FOLDER]`."""

import sys

from jaxflip.mesh import main

sys.exit(main())
