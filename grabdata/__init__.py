"""grabdata: motion capture of human grasping → schema-versioned ML datasets → robots.

The package is organised by concern (see ``README.md`` and ``DESIGN.md``):
``io`` holds file formats, ``schema`` and ``store`` the dataset root,
``pipeline`` the stage runner, and each stage its own subpackage.
"""

__version__ = "0.1.0"
