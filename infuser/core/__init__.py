"""The model: streams and their windows, interpolation, solvers, networks,
normalisation, the four policies and the behaviour-cloning loss. Nothing here
touches a simulator, a file or the command line."""
