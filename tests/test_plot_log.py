"""scripts/plot_train_log.py: reads a resumed run's log (later rows win) and writes a picture."""

import csv

import cv2


def test_plot_dedups_resumed_rows_and_writes_png(script, tmp_path):
    mod = script("plot_train_log")
    log = tmp_path / "log.csv"
    fields = ["step", "loss", "re0_deg", "re1_deg", "te0_mm", "te1_mm"]
    rows = [[s, 1.0, 100 - s, 90 - s, 200 - s, 150 - s] for s in (10, 20, 30)]
    rows += [[20, 1.0, 5.0, 4.0, 3.0, 2.0], [30, 1.0, 6.0, 5.0, 4.0, 3.0]]  # resumed after step 10
    with open(log, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        w.writerows(rows)
    steps, cols = mod.read_log(str(log))
    assert steps.tolist() == [10, 20, 30]
    assert cols["re0_deg"].tolist() == [90.0, 5.0, 6.0]
    out = tmp_path / "curves.png"
    assert mod.main([str(log), "--out", str(out), "--window", "2"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (600, 640, 3)
    assert (img < 250).any()  # something was drawn
