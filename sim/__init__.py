"""The airway simulator: geometry, trajectories, rendering, labels and datasets; lands with issue #3."""
