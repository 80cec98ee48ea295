"""Sub-commands of the ``mipstereo`` command line, one module each (see ``mipstereo.cli``)."""
