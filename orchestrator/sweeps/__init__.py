"""Many runs of scenarios: experiments (laws x lags x seeds), the runner with its process pool
and Dask backend, progress, the Parquet results store and its report, the stability map.

Rule: imports cosim/, scenarios/ and design/; never ssp/, hil/, cli/.
"""
