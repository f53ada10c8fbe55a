pretty_name: "occgen pairs"
tags:
  - "occgen"
  - "face-recognition"
  - "occlusion"
  - "active-perception"
configs:
  - config_name: "pairs"
    default: true
    data_files:
      - split: "train"
        path: "part-*.parquet"
dataset_info:
  config_name: "pairs"
  features:
    - name: "sample_id"
      dtype: "int64"
    - name: "face_id"
      dtype: "string"
    - name: "identity"
      dtype: "string"
    - name: "object_id"
      dtype: "string"
    - name: "image"
      dtype: "image"
    - name: "label"
      dtype:
        class_label:
          names:
            "0": "none"
            "1": "left"
            "2": "right"
            "3": "up"
            "4": "down"
    - name: "occlusion"
      dtype: "float32"
    - name: "trial_direction"
      dtype:
        class_label:
          names:
            "0": "none"
            "1": "left"
            "2": "right"
            "3": "up"
            "4": "down"
    - name: "trial_index"
      dtype: "int32"
    - name: "trial_distance"
      dtype: "float32"
    - name: "next_image"
      dtype: "image"
    - name: "needed_distance"
      dtype: "float32"
    - name: "target_image"
      dtype: "image"
    - name: "ratio"
      dtype: "float32"
    - name: "brightness"
      dtype: "float32"
    - name: "contrast"
      dtype: "float32"
    - name: "noise_sigma"
      dtype: "float32"
    - name: "recrop_dx"
      dtype: "float32"
    - name: "recrop_dy"
      dtype: "float32"
    - name: "jpeg_quality"
      dtype: "int32"
  splits:
    - name: "train"
      num_examples: 4
      num_bytes: 87995
# license: the terms of your inputs bind this data (COCO: annotations CC BY 4.0, photos their Flickr licenses; faces: their dataset's terms). Set it here, e.g. license: other
