"""The napari plugin of iimdepth (npe2 manifest ``napari.yaml``; install with ``pip install 'iimdepth[napari]'``).

Contributions, each a thin layer over the package (nothing here is imported by the core, and napari
is imported only inside these modules):

- a reader (`_reader.get_reader`): a raw capture (an EIA image, with the white/dark frames found as
  ``iimdepth run`` finds them, or a capture folder) or a folder of views opens as two layers, the
  centre view and the views as a stack with a slider per view axis; an OME-TIFF map iimdepth wrote
  opens at its physical scale;
- the dock widget "Estimate depth" (`_widget.estimate_depth_widget`): method, weighted median
  filter, star interval and optics; runs in a worker thread with a progress bar and adds the
  disparity and metric depth maps (scaled in micrometres) and the coloured point cloud (3-D points);
- a writer (`_writer.write_map`): a depth or disparity layer to an OME-TIFF with its physical pixel
  size and value unit (`iimdepth.io.ome`).
"""
