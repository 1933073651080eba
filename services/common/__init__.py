"""The contract layer every service shares: keys, messages, ids, settings, defaults, the Zenoh
adapter, the receive loop, the session lifecycle, liveliness and the outbox. It imports no
service, job or storage (import-linter checks it)."""
