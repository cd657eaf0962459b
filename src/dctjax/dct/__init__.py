"""The paper's DCT: the Table 2-3 values (`_driveline`), the Figure 1 network with its named
coordinates and four states (`_topology`), the complete parameter sets (`_params`) and the
powertrain as wiring of the components into one hybrid system (`_powertrain`)."""
