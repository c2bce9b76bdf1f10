"""The virtual rig: a simulated physical cart-pole that writes contract logs."""
