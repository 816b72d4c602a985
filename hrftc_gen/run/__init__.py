"""Running: the engines that evaluate a step (symbolic, compiled C, the batch engine),
scenarios and their families, closed- and open-loop simulation, co-simulation of the FMUs,
figures. Imports the symbolic and emission stages."""
