"""Make every figure the documentation shows, into docs/figures/, from the presets:
``python docs/make_figures.py`` (a few minutes: the presets' sessions, the ablation's seven
200-trial sessions, the comparison's four and the encoders-against-IMUs pair).

Each figure is what ``rehab-ilc simulate --preset P`` (or ``ablation``, ``compare``, ``sensors``) writes,
under the name the pages use.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import rehab_ilc  # noqa: E402

FIGURES = Path(__file__).resolve().parent / "figures"

# preset -> {figure of SessionResult.plot: file name under docs/figures}
SESSIONS = {
    "paper": {
        "fig5_angles": "fig5_angles.png",
        "fig6_position_convergence": "fig6_position_convergence.png",
        "fig7_velocity_errors": "fig7_velocity_errors.png",
        "fig8_velocity_convergence": "fig8_velocity_convergence.png",
    },
    "robust": {"fig6_position_convergence": "robust_fig6_position_convergence.png"},
    "impedance": {
        "fig6_position_convergence": "impedance_fig6_position_convergence.png",
        "fig11_contact_force": "fig11_contact_force.png",
        "impedance_residual": "impedance_residual.png",
    },
    "impedance-pam": {"pressures": "impedance_pam_pressures.png", "impedance_residual": "impedance_pam_residual.png"},
}


def main() -> None:
    FIGURES.mkdir(exist_ok=True)
    for preset, figures in SESSIONS.items():
        result = rehab_ilc.simulate(rehab_ilc.load_config(preset=preset))
        for name, file in figures.items():
            result.plot(name).savefig(FIGURES / file, dpi=100)  # as the CLI writes them
            print(FIGURES / file)
    with tempfile.TemporaryDirectory() as tmp:
        exe = [sys.executable, "-m", "rehab_ilc.cli"]
        subprocess.run([*exe, "ablation", "--out", f"{tmp}/ablation"], check=True)
        shutil.copy(f"{tmp}/ablation/ablation.png", FIGURES / "ablation.png")
        subprocess.run(
            [
                *exe,
                "compare",
                "--preset",
                "impedance",
                "--controllers",
                "pd,pid_ilc,ailc,combined",
                "--out",
                f"{tmp}/compare",
            ],
            check=True,
        )
        shutil.copy(f"{tmp}/compare/compare.png", FIGURES / "compare_impedance.png")
        subprocess.run([*exe, "sensors", "--preset", "impedance-pam", "--out", f"{tmp}/sensors"], check=True)
        shutil.copy(f"{tmp}/sensors/sensors.png", FIGURES / "sensors_impedance_pam.png")
    print(*(FIGURES / f for f in ("ablation.png", "compare_impedance.png", "sensors_impedance_pam.png")), sep="\n")


if __name__ == "__main__":
    main()
