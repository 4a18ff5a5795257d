"""Fixtures of the flow tests: a small generated site and one clean run of it, shared by the modules."""

import time
from pathlib import Path

import pytest

from bimlabel_core.synth.demo_site import make_demo_site
from tests.flows.test_label_site import SMALL, bimlabel


@pytest.fixture(scope="session")
def truth_site(tmp_path_factory) -> Path:
    """The demo site with its true poses (no SfM): 2 dates x 8 photos of 640 x 480."""
    folder = tmp_path_factory.mktemp("site")
    return make_demo_site(folder, SMALL, run_sfm=False)["truth"]


@pytest.fixture(scope="session")
def clean_run(truth_site, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    start = time.perf_counter()
    result = bimlabel("label", truth_site, "--out", out, "--quiet")
    return out, result, time.perf_counter() - start
