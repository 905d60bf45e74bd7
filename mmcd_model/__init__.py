"""mmcd_model: the MMCD teacher (RGB + LiDAR), the KD student (RGB), training and evaluation."""
