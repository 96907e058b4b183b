"""Run in a subprocess by test_bad_input.py: feeds the FMUs bad input and prints what happened as JSON.

A crash of the host would show up as a non-zero exit code without the JSON line.
"""
import json
import math
import resource
import sys

from orchestrator.engine.fmu import FmuUnit
from probe_common import attempt  # the probes run as scripts from this folder


def main(fmu_dir, case):
    out = {}
    if case == "bad-input":
        u = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam")
        u.initialize(0.0)
        out["good_step"] = attempt(lambda: u.do_step(0.0, 0.01))
        u.set_real([u.ref("tau_1"), u.ref("F_a")], [math.nan, math.inf])
        out["nan_input"] = attempt(lambda: u.do_step(0.01, 0.01))
        u.set_real([u.ref("tau_1"), u.ref("F_a")], [0.5, 0.0])
        out["zero_step"] = attempt(lambda: u.do_step(0.01, 0.0))
        out["negative_step"] = attempt(lambda: u.do_step(0.01, -0.1))
        out["wrong_time"] = attempt(lambda: u.do_step(0.5, 0.01))
        out["recovers"] = attempt(lambda: u.do_step(0.01, 0.01))
        u.close()
        for params, key in (({"EI": -1.0}, "bad_parameter"), ({"N": 0}, "bad_N"), ({"K": math.nan}, "nan_parameter"),
                            ({"act_2_b": 3.0}, "bad_actuator")):
            b = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam_bad")
            b.initialize(0.0, params)
            out[key] = attempt(lambda: b.do_step(0.0, 0.01))
            b.close()
        o = FmuUnit(f"{fmu_dir}/Object.fmu", "object_bad")
        o.initialize(0.0, {"r1": -0.5, "m_o": 0.0})
        out["bad_object_parameters"] = attempt(lambda: o.do_step(0.0, 0.01))
        o.close()
    elif case == "instantiate-free":
        rss = []
        for i in range(100):
            u = FmuUnit(f"{fmu_dir}/Beam.fmu", f"beam{i}")
            u.initialize(0.0)
            u.do_step(0.0, 0.01)
            u.close()
            rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        out["rss_kib_after_10"] = rss[9]
        out["rss_kib_after_100"] = rss[-1]
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
