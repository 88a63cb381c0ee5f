"""Networks shared by the base and the proxies: the action expert and the flow policy around it."""
