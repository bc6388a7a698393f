"""`python -m linslam`: the core CLI (`solve`, `synth`) without the harness's commands."""

import sys

from linslam.cli import main

sys.exit(main())
