"""End-to-end runs built from the package's steps: the demo and the Aachen v1.1 pipeline."""
