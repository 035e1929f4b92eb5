#!/usr/bin/python3
"""InsMOS training sidecar: simulate, fit, predict, evaluate, export, macs.

Run it with the project's venv (scripts/setup.sh prints its path), e.g.
``$INSMOS_VENV/bin/python training/train.py simulate --out /tmp/sim --scans 100``.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from insmos_train.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
