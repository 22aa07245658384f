"""The lab that scores controllers: ``evaluate`` (Table I in lockstep simulation),
``bench`` (speed), ``plots``. The one place in ``offboard`` that drives ``sitl_plant``."""
