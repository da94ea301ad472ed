"""Everything that is not I/O or GUI: body model, point clouds, the PINA fit, meshing, metrics. No Qt here."""
