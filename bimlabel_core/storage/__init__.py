"""Photos and inputs from local folders, SMB, SFTP and S3 (fsspec): listing, fetching, revalidating.

``photos`` lists and downloads photos, ``inputs`` copies and revalidates remote inputs; both connect
through ``connections`` (retries), take turns through ``gates`` (per-server login and transfer limits),
read folders through ``listing`` and copy files through ``chunked_copy``. ``options`` turns the site's
storage tables into fsspec options, ``redaction`` keeps secrets out of messages, ``errors`` says what
failed and what is retried.
"""
