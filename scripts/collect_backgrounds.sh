#!/usr/bin/env bash
# Collect real photographs for render backgrounds and textures (crt6d synth --backgrounds DEST,
# crt6d train --backgrounds DEST) from Debian's wallpaper packages.
#
#   sudo scripts/collect_backgrounds.sh /work/backgrounds     # apt-installs the packages, then copies
#
# Installs gnome-backgrounds, plasma-workspace-wallpapers, mate-backgrounds, ukui-wallpapers,
# lomiri-wallpapers and sway-backgrounds (licences: /usr/share/doc/PKG/copyright; CC-BY(-SA), GPL,
# CC0, MIT-style: fine to train on, never commit the images), then writes each distinct picture once
# to DEST as JPEG (longest side at most 2048 px): resolutions of the same picture are merged (8x9
# difference hash, Hamming distance <= 6, the largest kept), screenshots and mate's abstract/ folder
# are skipped, and so is what looks like flat colour or smooth abstract art: fewer than 20 colours
# (of 512 RGB cells), under 9 % of pixels with a strong gradient, or over 90 % of pixels equal to
# their 3x3 median. Set SKIP_APT=1 to use what is installed already; PYTHON picks the interpreter
# (needs numpy + opencv, e.g. the project's virtualenv).
set -euo pipefail
DEST=${1:?usage: collect_backgrounds.sh DEST}
PKGS="gnome-backgrounds plasma-workspace-wallpapers mate-backgrounds ukui-wallpapers lomiri-wallpapers sway-backgrounds"
if [ "${SKIP_APT:-0}" != 1 ]; then
  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $PKGS
fi
mkdir -p "$DEST"
"${PYTHON:-python3}" - "$DEST" <<'PY'
import glob, sys
from pathlib import Path

import cv2
import numpy as np

dest = Path(sys.argv[1])
files = sorted({str(Path(f).resolve()) for d in ("/usr/share/backgrounds", "/usr/share/wallpapers")
                for f in glob.glob(d + "/**/*", recursive=True)
                if f.lower().endswith((".jpg", ".jpeg", ".png", ".webp")) and "screenshot" not in f.lower()
                and "/abstract/" not in f})
groups = []  # [hash bits, pixels, path, keep]
for f in files:
    im = cv2.imread(f, cv2.IMREAD_COLOR)
    if im is None or min(im.shape[:2]) < 400:
        continue
    h, w = im.shape[:2]
    s = cv2.resize(im, (1024, max(1, round(1024 * h / w))), interpolation=cv2.INTER_AREA)
    g = cv2.cvtColor(s, cv2.COLOR_BGR2GRAY)
    t = cv2.resize(g, (9, 8), interpolation=cv2.INTER_AREA).astype(np.int16)
    bits = (t[:, 1:] > t[:, :-1]).ravel()
    q = (s[::2, ::2] // 32).reshape(-1, 3).astype(np.int32)
    n_col = len(np.unique(q[:, 0] * 64 + q[:, 1] * 8 + q[:, 2]))
    small = cv2.resize(s, (512, max(1, round(512 * h / w))), interpolation=cv2.INTER_AREA)
    gs = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(np.float32)
    strong = float((np.hypot(cv2.Sobel(gs, cv2.CV_32F, 1, 0), cv2.Sobel(gs, cv2.CV_32F, 0, 1)) > 40).mean())
    flat = float((np.abs(g.astype(np.float32) - cv2.medianBlur(g, 3)) < 0.5).mean())
    keep = n_col >= 20 and strong >= 0.09 and flat <= 0.9
    for grp in groups:
        if np.count_nonzero(grp[0] != bits) <= 6:
            if h * w > grp[1]:
                grp[1:] = [h * w, f, keep]
            break
    else:
        groups.append([bits, h * w, f, keep])
n = 0
for _, _, f, keep in groups:
    if not keep:
        continue
    im = cv2.imread(f, cv2.IMREAD_COLOR)
    h, w = im.shape[:2]
    sc = min(1.0, 2048 / max(h, w))
    if sc < 1:
        im = cv2.resize(im, (round(w * sc), round(h * sc)), interpolation=cv2.INTER_AREA)
    p = Path(f)
    name = (p.parts[4] + "_" + p.stem) if "/wallpapers/" in f else p.stem  # plasma: folder name
    cv2.imwrite(str(dest / f"{name}.jpg"), im, [cv2.IMWRITE_JPEG_QUALITY, 93])
    n += 1
print(f"{n} photographs of {len(groups)} distinct pictures ({len(files)} files) written to {dest}")
PY
