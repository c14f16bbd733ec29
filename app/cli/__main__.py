"""``python -m bpda_slam.app.cli``: the same as the ``bpda-slam`` command."""

from . import main

main()
