from console.cli import main


def test_demo_writes_pictures_and_curves(tmp_path, capsys):
    assert main(["demo", "--task", "tshirt", "--out", str(tmp_path)]) == 0
    pics = sorted((tmp_path / "tshirt").glob("step_*.png"))
    assert pics and pics[0].name == "step_000.png"
    assert (tmp_path / "tshirt" / "curves.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "tshirt" in out and str(tmp_path) in out
