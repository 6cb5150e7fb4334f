"""The ``dcmik`` command line: one thin module per command over the library."""
