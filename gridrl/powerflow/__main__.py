"""``python -m gridrl.powerflow [--force]``: build gridrl's native power-flow solver (``gridrl.powerflow.native``)."""

from gridrl.powerflow.native import main

main()
