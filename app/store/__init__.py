"""Persistence shared by API and workers: engine/session, models, repositories, job queue, blobs, index.

Never imports fastapi.
"""
