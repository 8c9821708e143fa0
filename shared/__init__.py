"""Messages, keys, bus, config, camera and geometry: what more than one service imports."""
