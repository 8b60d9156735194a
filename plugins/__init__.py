"""mlmd's built-in plugins, one folder per kind of component.

Each is registered through the ``mlmd`` entry-point group in pyproject.toml, exactly as a
third-party plugin package would be.
"""
