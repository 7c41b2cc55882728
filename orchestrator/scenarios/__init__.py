"""A scenario from file to results: the schema and its guards, the system assembled from it
(through cosim.registry), the metrics, the output folder and the plots.

Rule: imports cosim/, design/ (designed gains), fmus and hardware's prototype definition;
never sweeps/, ssp/, hil/, cli/.
"""
