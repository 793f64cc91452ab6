"""Reading and writing: table schemas, atomic Parquet files, videos and images."""
