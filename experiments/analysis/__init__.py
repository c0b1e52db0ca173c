"""Analysis of the sweeps: statistics (stats), result rows, tables and figures."""
