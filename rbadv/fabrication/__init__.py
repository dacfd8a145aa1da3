"""Objects you can make: palettes of real materials, a continuous field rounded onto one with its
ten moments kept exact by infill (``assignment``), and the parts exported for printing (``export``)."""
