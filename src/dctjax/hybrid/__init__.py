"""The generic hybrid engine: lumped torsional networks with exact Lagrange locks (`_network`),
solver construction (`_solvers`), and the phase-scan hybrid solve with its events, root finder,
step-size control, configuration and status (`_solve`). It knows no component and no DCT."""
