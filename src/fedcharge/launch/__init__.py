"""How `fedcharge train` starts Flower on this machine: the embedded simulation runtime or a private
local SuperLink; the run directory's lock, resume and final status."""
