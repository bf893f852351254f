"""Package-wide defaults, in one place (no heavy imports: the CLI reads these at start-up)."""

DEFAULT_GEOMETRY = "allison_tc210"
"""The converter geometry every command and function uses unless told otherwise (Allison TC-210)."""

DEFAULT_VEHICLE = "ic_bus_phev"
"""The vehicle preset used unless told otherwise (the seed's IC Bus PHEV school bus)."""
