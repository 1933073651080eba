"""Study server: FastAPI app for experimenters and tablets, bridged to Zenoh and storage."""
