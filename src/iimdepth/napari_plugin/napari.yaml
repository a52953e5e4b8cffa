name: iimdepth
display_name: iimdepth
schema_version: 0.2.1
contributions:
  commands:
    - id: iimdepth.get_reader
      title: Open a light-field capture or a folder of views
      python_name: iimdepth.napari_plugin._reader:get_reader
    - id: iimdepth.write_map
      title: Save a depth or disparity map as OME-TIFF
      python_name: iimdepth.napari_plugin._writer:write_map
    - id: iimdepth.estimate_depth_widget
      title: Estimate depth
      python_name: iimdepth.napari_plugin._widget:estimate_depth_widget
  readers:
    - command: iimdepth.get_reader
      filename_patterns: ["*.png", "*.tif", "*.tiff", "*.jpg", "*.jpeg", "*.bmp"]
      accepts_directories: true
  writers:
    - command: iimdepth.write_map
      layer_types: ["image"]
      filename_extensions: [".ome.tif", ".ome.tiff"]
      display_name: iimdepth map (OME-TIFF)
  widgets:
    - command: iimdepth.estimate_depth_widget
      display_name: Estimate depth
