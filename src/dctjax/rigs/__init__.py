"""Test rigs built from the engine and the components with no change to either: the Modelica
CoupledClutches reference (`_coupled_clutches`)."""
