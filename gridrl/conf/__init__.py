"""Configs shipped inside the package (Hydra search path ``pkg://gridrl.conf``): the bundled grid overlays."""
