"""The missions shipped with qpsfly (installed as ``qpsfly.missions``).

The TOML files live in the repository's top-level ``missions/`` folder; pyproject maps this
folder onto the package ``qpsfly.missions`` so that an installed wheel carries them too.
Locate one with :func:`qpsfly.app.resources.shipped_mission`.
"""
