"""Study sweeps and the frame-period frontier."""
