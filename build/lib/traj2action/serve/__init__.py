"""Network policy serving: a websocket server and client speaking the openpi client protocol."""
