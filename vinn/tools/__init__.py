"""What runs beside the service: the CLI, benchmarks, soak and isolation clients, the SUMO bridge."""
