"""Data and I/O: the content-addressed store, the typed artifact readers, the BOP format, the figures."""
