"""The paper's control equations as pure code: numpy-free floats, no I/O, no clock.

Module to equation map: ``aneso`` (10), (24), (31); ``translational`` (24)-(29);
``attitude`` (27)-(29), (32)-(35); ``rate_loop`` (31), (36); ``allocation`` (7);
``thrust_model`` (normalized thrust); ``pid`` the PX4-style comparator; ``cascade`` the
Table I controllers.
"""
