"""uwbposed: control robots with body postures sensed by wearable UWB radios."""

__version__ = "0.1.0"
