"""BuildScan's processing core: plain functions over numpy arrays, no Qt, no pyvista."""
