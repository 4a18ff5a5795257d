"""Tests of bimlabel_core.storage.gates: per-server login and transfer gates, shared by the fetches given
the same TransferGates (on a real Samba server, tests/smb_server.py, for batches fetching at once)."""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from bimlabel_core.storage.gates import MAX_TRANSFERS_PER_SERVER, TransferGates
from bimlabel_core.storage.photos import FetchResult, fetch_files, list_images
from tests.bimlabel_core.storage.storage_cases import assert_same_files, write_photos


def test_one_server_has_one_set_of_gates_per_transfer_gates():
    gates = TransferGates()
    smb = gates.for_server("smb", "NAS.example", 445)
    assert gates.for_server("smb", "nas.example", 445) is smb  # host names compare case-insensitively
    assert gates.for_server("smb", "nas.example", 1445) is not smb
    assert gates.for_server("sftp", "nas.example", 445) is not smb
    assert TransferGates().for_server("smb", "nas.example", 445) is not smb  # another caller's gates


def _free_slots(semaphore: threading.BoundedSemaphore) -> int:
    taken = 0
    while semaphore.acquire(blocking=False):
        taken += 1
    for _ in range(taken):
        semaphore.release()
    return taken


def test_an_sftp_server_reads_one_file_at_a_time_and_others_several():
    gates = TransferGates()
    assert _free_slots(gates.for_server("sftp", "nas", 22).transfers) == 1
    assert _free_slots(gates.for_server("smb", "nas", 445).transfers) == MAX_TRANSFERS_PER_SERVER
    assert _free_slots(gates.for_server("s3", "", None).transfers) == MAX_TRANSFERS_PER_SERVER


def test_a_listing_waits_for_the_login_gate_of_the_gates_it_is_given(tmp_path):
    write_photos(tmp_path / "src", count=2, size=100)
    url = str(tmp_path / "src")
    gates = TransferGates()
    with ThreadPoolExecutor(max_workers=1) as pool:
        with gates.for_server("file", "", None).login:
            listing = pool.submit(list_images, url, gates=gates)
            time.sleep(0.2)
            assert not listing.done()  # waits for the login held here
            assert len(list_images(url)) == 2  # a listing with gates of its own is not held up
        assert len(listing.result(timeout=10)) == 2


@pytest.mark.parametrize("kill", [False, True], ids=["steady", "server-restarted"])
def test_concurrent_batches_share_one_smb_connection_without_failures(smb_server, tmp_path, kill):
    """Several batches fetching at once through one TransferGates (the flow's overlapped fetch tasks,
    which share tasks.fetch.transfer_gates(); 4 download threads each): every file arrives, also when smbd is
    killed and restarted mid-run; no batch's retry tears down the connection the others are reading
    on, and no concurrent login is refused."""
    import smbclient

    smbclient.reset_connection_cache()
    photos = write_photos(smb_server.root / "many", count=48, size=1_500_000)
    url, options = smb_server.url("many"), smb_server.storage_options()
    files = list_images(url, options)
    batches = [files[i::6] for i in range(6)]
    gates = TransferGates()
    done = []
    restart = threading.Timer(0.3, smb_server.start)

    def kill_after_tenth(result: FetchResult, count: int, total: int) -> None:
        done.append(result)
        if kill and len(done) == 10:
            smb_server.kill()
            restart.start()

    def fetch(batch):
        return fetch_files(batch, url, tmp_path / "dest", options, retries=4, backoff_s=(0.2, 0.5, 1.0),
                           on_progress=kill_after_tenth, gates=gates)

    try:
        with ThreadPoolExecutor(max_workers=len(batches)) as pool:
            reports = list(pool.map(fetch, batches))
    finally:
        if kill:
            restart.join()
    assert [r.failed for r in reports] == [()] * len(batches)
    assert sorted(n for r in reports for n in r.fetched) == sorted(photos)
    if kill:
        assert max(r.attempts for r in done) > 1  # the kill did interrupt transfers
    assert_same_files(tmp_path / "dest", photos)
