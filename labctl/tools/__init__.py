"""Tools for testing a lab's network: Linux network namespaces as hosts, a fault-injecting TCP proxy."""
