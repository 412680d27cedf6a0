"""Regenerate the shipped model meshes: `python -m jaxflip.data [--out FOLDER]`."""

import sys

from jaxflip.mesh_sdf import main

sys.exit(main())
