"""fruittrack: spatio-temporally consistent fruit instance mapping from RGB-D sessions.

Importing the package does nothing observable; heavy dependencies are imported by the commands that need them.
"""

__version__ = "0.1.0"
