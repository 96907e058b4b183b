"""Design sweep behind docs/design_report.md: orders, weights and mesh sizes.

Prints, for the default plant (N = 10): orders 2..12 with passivity 'check' and
'enforce'; the input-weight trade-off at order 4; and the default design for
N = 10, 20, 50. Every number in the design report comes from this script.

Run: python benchmarks/design_sweep.py
"""
from fmus.controller.design import design_reduced_controller
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant


def row(d):
    c = d.certificate
    return (f"passive {str(c['passive']):5s} enforced {str(d.passivity_enforced):5s} "
            f"minEig(Rc) {c['Rc_min_eig']:+.2e} popov {c['popov_min']:+.2e} "
            f"maxRe {d.closed_loop_max_real_part:+.2e} tail {d.metrics['theta_b_tail_ratio']:.4f} "
            f"dev {d.metrics['theta_b_deviation_ratio']:.3f}")


def main():
    plant = assemble_plant(PlantParameters())
    print("N = 10, Qt = I, Rt = 1e-3 I")
    for mode in ("check", "enforce"):
        for r in range(2, 13):
            print(f"  order {r:2d} {mode:7s} " + row(design_reduced_controller(plant, r, passivity=mode)))
    print("order 4, Qt = I, input weight trade-off (passivity enforce)")
    for g in (1e-1, 1e-2, 1e-3, 1e-4):
        print(f"  Rt = {g:.0e} I " + row(design_reduced_controller(plant, 4, 1.0, g, passivity="enforce")))
    print("default design (order 4, Qt = I, Rt = 1e-3 I, enforce) for finer meshes")
    for N in (10, 20, 50):
        d = design_reduced_controller(assemble_plant(PlantParameters(N=N)), 4, passivity="enforce")
        print(f"  N = {N:3d} mu_1..6 = {', '.join(f'{m:.3f}' for m in d.mu[:6])}  " + row(d))


if __name__ == "__main__":
    main()
