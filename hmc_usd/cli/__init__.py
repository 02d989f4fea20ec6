"""The ``hmc-usd`` command line (click): one module per command, loaded lazily."""
