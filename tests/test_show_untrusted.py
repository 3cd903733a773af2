"""`n2n data show` reads untrusted datasets too: no code in a pickle may run, bad files are one line."""
import os
import pickle
from pathlib import Path

from fixtures import make_gnm
from n2n.cli import main


class Evil:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_show_refuses_a_malicious_pickle(tmp_path, capsys):
    root = make_gnm(tmp_path / "d", n_train=1, n_test=1, T=12)
    traj = "crowd_0000"
    marker = tmp_path / "PWNED"
    (root / traj / "traj_data.pkl").write_bytes(pickle.dumps({"position": Evil(marker), "yaw": 0}))
    code = main(["data", "show", str(root), "--traj", traj, "--frame", "0", "--out", str(tmp_path / "f.png")])
    err = capsys.readouterr().err
    assert code == 2 and "refused" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()


def test_show_corrupt_image_is_one_line(tmp_path, capsys):
    root = make_gnm(tmp_path / "d", n_train=1, n_test=1, T=12)
    (root / "crowd_0000" / "3.jpg").write_bytes(b"not a jpeg")
    code = main(["data", "show", str(root), "--traj", "crowd_0000", "--frame", "3", "--out", str(tmp_path / "f.png")])
    err = capsys.readouterr().err
    assert code == 2 and "unreadable image" in err and "Traceback" not in err
    assert main(["data", "show", str(root), "--traj", "crowd_0000", "--frame", "2", "--out", str(tmp_path / "ok.png")]) == 0
    assert (tmp_path / "ok.png").stat().st_size > 0
