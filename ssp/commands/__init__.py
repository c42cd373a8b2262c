"""Layer 6, the ``ssp`` subcommands (one module each, registered by :mod:`ssp.cli`): they parse
flags (and their environment defaults) and call the layers below.
"""
