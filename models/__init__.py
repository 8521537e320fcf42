"""Physics and controllers of the barrel-cover hydraulic servo (the bottom layer)."""
