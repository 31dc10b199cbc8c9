"""The ``dtpro`` command line: one parser, subcommands dispatched lazily to each half.

- :mod:`dtpro_cli.data`: ``dtpro data …`` -> :mod:`training` (datasets; gymnasium, h5py);
- :mod:`dtpro_cli.train`: ``train``, ``eval``, ``plans``, ``results``, ``export`` -> :mod:`training` (torch);
- :mod:`dtpro_cli.serve`: ``serve`` -> :mod:`serving` (no torch); ``drive``, ``loadtest`` -> :mod:`clients`.

Building the parser imports only :mod:`serving.settings` (pydantic-settings, for the serve flags);
every handler imports its half inside itself, so ``dtpro serve`` runs where ``training/`` is not
installed (the serving image) and ``dtpro --help`` is instant. Nothing imports this package.
"""
