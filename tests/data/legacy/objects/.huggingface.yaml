pretty_name: "occgen objects"
tags:
  - "occgen"
  - "face-recognition"
  - "occlusion"
  - "active-perception"
configs:
  - config_name: "objects"
    default: true
    data_files:
      - split: "train"
        path: "part-*.parquet"
dataset_info:
  config_name: "objects"
  features:
    - name: "object_id"
      dtype: "string"
    - name: "split"
      dtype: "string"
    - name: "image_id"
      dtype: "int64"
    - name: "ann_id"
      dtype: "int64"
    - name: "category_id"
      dtype: "int32"
    - name: "category"
      dtype: "string"
    - name: "file_name"
      dtype: "string"
    - name: "bbox"
      sequence: "float32"
    - name: "crop_box"
      sequence: "int32"
    - name: "width"
      dtype: "int32"
    - name: "height"
      dtype: "int32"
    - name: "object_pixels"
      dtype: "int64"
    - name: "kept_fraction"
      dtype: "float32"
    - name: "coverage"
      dtype: "float32"
    - name: "image"
      dtype: "image"
  splits:
    - name: "train"
      num_examples: 15
      num_bytes: 231436
# license: the terms of your inputs bind this data (COCO: annotations CC BY 4.0, photos their Flickr licenses; faces: their dataset's terms). Set it here, e.g. license: other
