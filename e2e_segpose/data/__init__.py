"""Data: BOP-format I/O, synthetic scenes, rendering, augmentation and grid targets."""
