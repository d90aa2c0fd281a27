"""The package version, in one place: ``maxentdp.__version__``, the checkpoints' and run files' ``package_version``
and the installed distribution's version (``pyproject.toml`` reads it from here) are this string. A module of its
own, importing nothing, so that the modules that record it need not import the package itself."""

__version__ = "0.1.0"
