"""The second look: the held container measured once it is lifted (`held.stage.measure_held`)."""
