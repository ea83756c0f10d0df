"""Results out: VTU/PVD series, PNG previews and the run report."""
