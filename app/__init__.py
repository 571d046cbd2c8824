"""The sparseshape retrieval service: settings, HTTP API, persistence shared with the workers."""
