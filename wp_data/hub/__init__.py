"""Datasets and prior caches to and from the Hugging Face Hub."""
