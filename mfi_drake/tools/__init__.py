"""Tools around the controller: certificates, reproduction, benchmarks."""
