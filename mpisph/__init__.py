"""mpisph: MPI-parallel, PETSc-backed incompressible SPH (ISPH) for two-phase flows.

Implements Cordeiro et al. (2014): ISPH by the projection method, Xu particle
shifting with Taylor correction, the level-set interface correction and mass
redistribution.  Importing the package does no work: MPI and PETSc are
initialised by the command line (cli.py) or by the caller.
"""
__version__ = "0.1.0"
