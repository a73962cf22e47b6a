"""A split mission: ``dmarl serve`` holds the policy, the descriptor database and the
recorder; one ``dmarl agent`` per drone flies it (messages: ``messages``; the agent's rules:
``protocol``; the server's sessions and ``RemoteLink``: ``remote``; gRPC: ``grpc_io``, its
only importer)."""
