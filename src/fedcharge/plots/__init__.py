"""The paper's figures (matplotlib, Agg): Fig. 3 trips, Fig. 5 training, Fig. 6 the week."""

#: written into every PNG fedcharge draws: ``--out`` replaces a figure that carries it, no other file
PNG_METADATA = {"Software": "fedcharge plot"}
PNG_MARKER = b"fedcharge plot"
