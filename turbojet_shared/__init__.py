"""The contract that the ECU and the plant simulator share, and nothing else.

The bottom layer of the house (``turbojet_shared`` → ``ecu``, ``plant_sim`` → ``turbojet``):

* :mod:`turbojet_shared.model` -- the engine model data (``data/engine.toml``) and its discretisation;
* :mod:`turbojet_shared.scenario` -- the scenario schema (references, faults, noise);
* :mod:`turbojet_shared.wire` -- the DBC, E2E protection, packing/parsing and quantisation;
* :mod:`turbojet_shared.bus` -- bus specs and opening a python-can bus;
* :mod:`turbojet_shared.realtime` -- rate keeping, FIFO priority, core affinity, tick counters;
* :mod:`turbojet_shared.cliargs` -- argument types and validation messages the entry points share.

It imports neither ``ecu`` nor ``plant_sim`` nor ``turbojet`` (the tools on top);
``tests/test_layers.py`` checks that.
"""
