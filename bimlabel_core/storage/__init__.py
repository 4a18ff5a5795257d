"""Photos and inputs from local folders, SMB, SFTP and S3 (fsspec): listing, fetching, revalidating."""
