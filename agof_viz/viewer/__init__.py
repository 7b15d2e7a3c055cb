"""The browser viewer: the viser scene of sensors and arm, the control panels, and the app wiring them."""
