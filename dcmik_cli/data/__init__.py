"""Data: the self-describing files dcmik reads and writes about arms: datasets (Parquet with the arm in
its metadata), measured poses of a real arm, targets, and the dataset generator behind ``gen-data``.
Imports ``geometry`` and below."""
