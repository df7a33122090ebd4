"""The project's integrators: they bridge iso-surfaces into Mitsuba 3.9.1 scenes."""
