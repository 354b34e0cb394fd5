"""Online estimation of the kite's state, glide ratio, steering loss and wind."""
