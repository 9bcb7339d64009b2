"""Fine-tuning: the trainer, bootstrapped supervision and the distributed set-up."""
