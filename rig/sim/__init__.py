"""The simulated studio: calibration boards, a synthetic clothed subject, renders and whole
synthetic sessions, all with exact ground truth. Its cameras, trigger box and their faults are
the product's simulated driver (:mod:`rig.drivers.simulated`), which this package builds on;
nothing outside ``rig.sim`` (and the tests and benchmarks) imports it. Every random draw takes
an explicit ``numpy.random.Generator``; the same seed gives the same bytes."""
