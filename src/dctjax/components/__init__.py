"""The powertrain's components, each owning its parameters and equations: the wet clutches and
their hydraulic actuation (`_clutch`, eq. 22), the synchroniser and its stages (`_synchroniser`,
eqs 26-29), the engine map (`_engine`), the road load (`_vehicle`, eq. 21) and the shift
controller (`_control`). They know only parameter and engine types."""
