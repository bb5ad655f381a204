"""SAVi slots: the frozen object-centric scene representation."""
