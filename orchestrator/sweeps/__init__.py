"""Many runs of scenarios: experiments (laws x lags x seeds), the runner and its two backends
behind one interface (the process pool, Dask), the Parquet results store and its report, the
stability map.

Rule: imports cosim/, scenarios/ and design/; never ssp/, hil/, cli/.
"""
