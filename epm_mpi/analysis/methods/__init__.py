"""The numerics of the analysis on plain arrays: fits, collapses, moments, the bootstrap, the systematic-interval
rule, and the stationarity check (the one module here that reads a results dict, for its block series). None
of them fills a report or knows an exponent's row: the modules of :mod:`..exponents` call them.
"""
