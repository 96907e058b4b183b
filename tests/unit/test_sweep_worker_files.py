"""A sweep worker keeps a bounded number of true-plant FMU folders (disk stays bounded in Monte Carlo sweeps)."""
import os

from orchestrator.engine import fmu as fmu_mod
from orchestrator.commands.sweep import worker as sweep


def test_forget_plants_keeps_recent_and_first_binary(tmp_path, monkeypatch):
    monkeypatch.setitem(sweep._WORKER, "dir", str(tmp_path))
    monkeypatch.setitem(sweep._WORKER, "files", {})
    monkeypatch.setitem(sweep._WORKER, "plant_order", [])
    monkeypatch.setattr(fmu_mod, "_EXTRACTED", {})
    monkeypatch.setattr(fmu_mod, "_BINARIES", {})
    extracted = {}
    for i in range(4):
        tag = f"plant_{i}"
        path = sweep._local_fmus(tag, {"Beam": b"zip"})[("Beam")]
        ex = tmp_path / f"fmu_{i}"
        (ex / "binaries").mkdir(parents=True)
        (ex / "binaries" / "lib.so").write_bytes(b"so")
        fmu_mod._EXTRACTED[(os.path.abspath(path), 3, 0)] = str(ex)
        if i == 0:  # the first copy of the shared library: later FMUs hard-link to it
            fmu_mod._BINARIES[("linux64/lib.so", "h")] = str(ex / "binaries" / "lib.so")
        sweep._WORKER["plant_order"].append(tag)
        extracted[tag] = ex
    sweep._forget_plants(keep=2)
    assert sweep._WORKER["plant_order"] == ["plant_2", "plant_3"]
    assert sorted(k[0] for k in sweep._WORKER["files"]) == ["plant_2", "plant_3"]
    assert not (tmp_path / "plant_0").exists() and not (tmp_path / "plant_1").exists()
    assert (tmp_path / "plant_3" / "Beam.fmu").exists()
    assert extracted["plant_0"].exists()  # holds the first library copy: kept
    assert not extracted["plant_1"].exists()
    assert extracted["plant_2"].exists() and extracted["plant_3"].exists()
    assert len(fmu_mod._EXTRACTED) == 2
