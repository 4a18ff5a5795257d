"""The realistic synthetic site (#23) through the command line: photos of the world as built, with
occluders and deviations the design does not hold, labelled from the design and validated against
the labels of the world itself."""

import dataclasses
import json

import numpy as np
import pytest

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.synth.demo_site import make_demo_site
from tests.flows.test_label_site import SMALL, bimlabel


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """The site and its truth labelled with the true poses; (site files, OUT, validate --json). One date,
    8 photos a ring: neighbours 45 degrees apart, close enough for occlusion = "multiview"."""
    root = tmp_path_factory.mktemp("realistic")
    settings = dataclasses.replace(SMALL, realistic=True, photos_per_ring=8, dates=("2026-06-15",))
    files = make_demo_site(root / "site", settings, run_sfm=False)
    out = root / "out"
    result = bimlabel("label", files["truth"], "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    _merged(out, "demo_realistic_truth")
    summary, _ = _label_and_validate(files["site"], "demo_realistic", out)
    return files, out, summary


def _merged(out, name: str) -> dict:
    """The site's three COCO files as one document, also written beside OUT as <name>.json."""
    documents = [json.loads((out / name / "dataset" / "annotations" / f"instances_{s}.json").read_text())
                 for s in ("train", "val", "test")]
    merged = {k: [r for d in documents for r in d[k]] for k in ("images", "annotations")}
    merged["categories"] = documents[0]["categories"]
    (out.parent / f"{name}.json").write_text(json.dumps(merged))
    return merged


def _label_and_validate(site, name: str, out) -> tuple[dict, dict]:
    """Site `name` labelled from `site`; (its validate --json against the truth's labels, its merged COCO)."""
    result = bimlabel("label", site, "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    merged = _merged(out, name)
    root = out.parent
    result = bimlabel("validate", root / f"{name}.json", root / "demo_realistic_truth.json", "--json")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout), merged


def test_the_world_holds_the_design_as_built_and_what_the_design_does_not(realistic):
    files, _, _ = realistic
    design, world = read_models([files["model"]]), read_models([files["world"]])
    design_ids, world_ids = set(design.column("global_id")), set(world.column("global_id"))
    deviations = json.loads((files["world"].parent / "deviations.json").read_text())
    missing = {n for n, what in deviations.items() if "missing" in what}
    by_name = dict(zip(design.column("name"), design.column("global_id"), strict=True))
    assert missing and {by_name[n] for n in missing} == design_ids - world_ids  # the rest keep their GlobalIds
    occluders = [n for n, g in zip(world.column("name"), world.column("global_id"), strict=True) if g not in design_ids]
    assert {"Crane mast", "Truck", "Worker 0", "Fence post 0", "Tree crown 0"} <= set(occluders)
    assert all(c == "" for n, c in zip(world.column("name"), world.column("category"), strict=True)
               if n in occluders)  # no rule maps them: they occlude, they are never labelled
    assert sum(what[0].startswith("moved") for what in deviations.values()) >= 3


def test_naive_labels_of_the_realistic_site_cover_occluders_which_precision_sees_and_p_o_does_not(realistic):
    _, _, summary = realistic
    assert summary["matched_by_ifc_guid"] == summary["matched"] > 100
    assert summary["p_o_mean"] > 0.9  # the paper's measure hardly moves ...
    assert summary["precision_mean"] < 0.95 and summary["pixel_precision"] < 0.9  # ... precision does
    assert summary["precision_mean"] < summary["p_o_mean"] - 0.02 and summary["iou_mean"] < 0.95
    assert summary["extra"] > 0  # labels of the missing elements and of elements hidden behind occluders


def _variant(files, out, name: str, occlusion: str) -> dict:
    """The site labelled with [labels] occlusion = `occlusion` as site `name`; its validate --json."""
    text = files["site"].read_text().replace('name = "demo_realistic"', f'name = "{name}"', 1)
    assert "[labels]" in text
    site = files["site"].with_name(f"{name}.toml")
    site.write_text(text.replace("[labels]", f'[labels]\nocclusion = "{occlusion}"', 1))
    summary, merged = _label_and_validate(site, name, out)
    return {"summary": summary, "annotations": merged["annotations"], "site": site}


@pytest.mark.parametrize("occlusion", ["points", "multiview"])
def test_occlusion_takes_the_occluders_out_of_the_labels_and_scores_each_label(realistic, occlusion):
    files, out, naive = realistic
    found = _variant(files, out, f"demo_realistic_{occlusion}", occlusion)
    summary = found["summary"]
    assert summary["pixel_precision"] > naive["pixel_precision"] + 0.01  # occluded pixels left out ...
    assert summary["p_o_mean"] > naive["p_o_mean"] - 0.05  # ... without losing much of the elements
    scores = [a["score"] for a in found["annotations"]]
    assert all(s is None or 0.0 <= s <= 1.0 for s in scores) and any(s is not None and s > 0.5 for s in scores)
    assert all(a["attributes"]["score"] == a["score"] for a in found["annotations"])
    naive_visible = {(a["image_id"], a["ifc_guid"]): a["visib_fract"] for a in _annotations(out, "demo_realistic")}
    lower = [a["visib_fract"] < naive_visible[(a["image_id"], a["ifc_guid"])] - 1e-9 for a in found["annotations"]
             if (a["image_id"], a["ifc_guid"]) in naive_visible]
    assert any(lower) and not any(a["visib_fract"] > naive_visible.get((a["image_id"], a["ifc_guid"]), 1.0) + 1e-9
                                  for a in found["annotations"])  # occluded pixels count as hidden
    name = f"demo_realistic_{occlusion}"
    before = (out / name / "dataset" / "annotations" / "instances_train.json").read_bytes()
    rerun = bimlabel("label", found["site"], "--out", out, "--quiet")
    assert rerun.returncode == 0, rerun.stderr
    report = json.loads((out / name / "report" / "run.json").read_text())
    assert all(o["cached_batches"] == o["batches"] for o in report["observations"])
    assert (out / name / "dataset" / "annotations" / "instances_train.json").read_bytes() == before


def _annotations(out, name: str) -> list[dict]:
    return _merged(out, name)["annotations"]


def test_naive_labels_carry_no_score(realistic):
    _, out, _ = realistic
    assert not any("score" in a or "score" in a["attributes"] for a in _annotations(out, "demo_realistic"))


def _injected(files, name: str, refine: bool):
    """The site with its registration 5 cm and 0.3 degrees off (a turn about the site, then a shift), and
    with [poses] refine = "icp" where asked."""
    from scipy.spatial.transform import Rotation

    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    rotation = Rotation.from_rotvec(np.radians(0.3) * axis).as_matrix()
    centre, shift = np.array([8.0, 6.0, 3.0]), 0.05 * np.array([0.6, -0.6, 0.5]) / np.linalg.norm([0.6, -0.6, 0.5])
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, centre - rotation @ centre + shift
    rows = "[" + ", ".join("[" + ", ".join(f"{v:.12g}" for v in row) + "]" for row in matrix) + "]"
    text = files["site"].read_text().replace('name = "demo_realistic"', f'name = "{name}"', 1)
    assert 'registration = "identity"' in text
    text = text.replace('registration = "identity"', f"registration = {{world_from_sfm = {rows}}}")
    site = files["site"].with_name(f"{name}.toml")
    site.write_text(text + ('\n[poses]\nrefine = "icp"\n' if refine else ""))
    return site


def test_a_registration_5_cm_and_0_3_degrees_off_is_refined_against_the_bim_surface(realistic):
    files, out, naive = realistic
    figures = {name: _label_and_validate(_injected(files, name, refine), name, out)[0]
               for name, refine in (("demo_realistic_off", False), ("demo_realistic_refined", True))}
    off, refined = figures["demo_realistic_off"], figures["demo_realistic_refined"]
    assert off["p_o_mean"] < naive["p_o_mean"] - 0.03  # the error costs labels ...
    assert refined["p_o_mean"] > naive["p_o_mean"] - 0.01 and refined["iou_mean"] > naive["iou_mean"] - 0.01
    report = json.loads((out / "demo_realistic_refined" / "cache" / "observations" / "2026-06-15"
                         / "registration.json").read_text())
    refinement = report["refinement"]
    assert refinement["applied"] and abs(refinement["turn_deg"] - 0.3) < 0.05, refinement
    assert np.allclose(report["world_from_sfm"], np.eye(4), atol=2e-3)  # the error taken back out
    assert "refinement" not in json.loads((out / "demo_realistic_off" / "cache" / "observations" / "2026-06-15"
                                           / "registration.json").read_text())
