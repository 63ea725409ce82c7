"""The Parquet store: layout, table schemas, atomic writes, provenance metadata."""
