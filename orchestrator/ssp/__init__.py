"""SSP 1.0 archives: export of a scenario, the archive reader with its limits, running an archive,
and the drivers of other FMI hosts (libcosim, Ecos) that run our archives.

Rule: imports cosim/ and scenarios/; never sweeps/, hil/, cli/.
"""
