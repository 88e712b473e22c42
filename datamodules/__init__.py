"""Dataset readers, the shared graph builder, caches and LightningDataModules for GAMDTP."""
