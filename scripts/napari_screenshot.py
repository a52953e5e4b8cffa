"""The README's picture of the napari plugin, made with napari's own screenshot of its window.

A capture (default: the bundled sample) opened with the iimdepth reader, "Estimate depth" run from
its dock widget (in napari's worker thread), the point cloud shown in 3-D. Needs a Qt binding and a
display (a virtual one is fine); the README's picture::

    xvfb-run -a -s "-screen 0 1600x1000x24" python scripts/napari_screenshot.py docs/img/napari_plugin.png \
        ../shared/data/lfm/antleg
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def main(out: str, capture: str | None = None, angles=(-20.0, 40.0, 150.0)) -> None:
    import napari
    import npe2
    from qtpy.QtWidgets import QApplication

    from iimdepth.io.inputs import default_input

    pm = npe2.PluginManager.instance()
    if "iimdepth" not in pm._manifests:  # an editable install without the entry point: register the manifest
        import iimdepth.napari_plugin as plugin

        pm.register(npe2.PluginManifest.from_file(Path(plugin.__file__).with_name("napari.yaml")))
    viewer = napari.Viewer(title="iimdepth in napari")
    viewer.window._qt_window.resize(1500, 860)
    layers = viewer.open(capture or str(default_input()), plugin="iimdepth")
    _, widget = viewer.window.add_plugin_dock_widget("iimdepth", "Estimate depth")
    widget.layer.value = layers[0]
    widget.method.value = "cost-volume"
    worker = widget()
    done = []
    worker.finished.connect(lambda: done.append(True))
    t0 = time.time()
    while not done and time.time() - t0 < 300:
        QApplication.processEvents()
        time.sleep(0.02)
    if not done:
        raise SystemExit("the depth estimate did not finish within 300 s")
    for layer in viewer.layers:
        layer.visible = "point cloud" in layer.name
    viewer.layers.selection.active = viewer.layers[-1]
    viewer.dims.ndisplay = 3
    viewer.scene.camera.angles = angles
    for _ in range(20):
        QApplication.processEvents()
        time.sleep(0.02)
    img = viewer.screenshot(canvas_only=False, flash=False)
    import cv2

    h, w = img.shape[:2]
    scale = min(1.0, 1000 / w)
    small = cv2.resize(img[..., :3], (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    cv2.imwrite(out, cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{out}: {small.shape[1]}x{small.shape[0]} px")
    viewer.close()


if __name__ == "__main__":
    main(*sys.argv[1:3]) if len(sys.argv) > 1 else main("docs/img/napari_plugin.png")
