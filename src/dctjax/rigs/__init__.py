"""Test rigs built from the engine and the components with no change to either: the Modelica
CoupledClutches reference (`_coupled_clutches`), and a drive with two synchronisers engaged one
after the other, each with its own stage slot (`_two_synchronisers`)."""
