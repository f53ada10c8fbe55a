pretty_name: "occgen features"
tags:
  - "occgen"
  - "face-recognition"
  - "occlusion"
  - "active-perception"
configs:
  - config_name: "features"
    default: true
    data_files:
      - split: "train"
        path: "part-*.parquet"
dataset_info:
  config_name: "features"
  features:
    - name: "sample_id"
      dtype: "int64"
    - name: "identity"
      dtype: "string"
    - name: "label"
      dtype:
        class_label:
          names:
            "0": "none"
            "1": "left"
            "2": "right"
            "3": "up"
            "4": "down"
    - name: "embedding"
      sequence: "float32"
    - name: "feature_map"
      sequence: "float16"
    - name: "mirror_embedding"
      sequence: "float32"
    - name: "mirror_feature_map"
      sequence: "float16"
  splits:
    - name: "train"
      num_examples: 4
      num_bytes: 112018
# license: the terms of your inputs bind this data (COCO: annotations CC BY 4.0, photos their Flickr licenses; faces: their dataset's terms). Set it here, e.g. license: other
