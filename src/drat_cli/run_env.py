"""The environment variables a training run reads, in a module without torch: the sweep
driver forwards them to its runs and the test suite's controller sets them, and neither
loads torch."""

# test hook: DRAT_FAULT="POINT:K" kills the process (os._exit(137), as SIGKILL would leave
# it) at POINT of iteration K, where POINT is "before-checkpoint", "after-snapshot" (iter_K.pt
# written, latest.pt not yet) or "after-checkpoint"; "raise:POINT:K" raises SimulatedCrash
# there instead, so that tests can crash and resume a run without starting a process
# (drat_cli.train.inject_fault)
FAULT_ENV = "DRAT_FAULT"
# set to anything but "" or "0": a run draws no PNGs at its end (test suites and batch
# machines that plot whole sweeps with `drat plot`; drawing takes longer than a smoke run)
NO_PLOTS_ENV = "DRAT_NO_PLOTS"
