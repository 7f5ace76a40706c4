"""The PLC interface: the register table (registers), the Modbus TCP/TLS server (server, with
mbap framing, pdu handling, guard: allow list, limits, rate-limited logs; tls: Modbus/TCP
Security), the RTU slave (rtu) and the PLC-side client (client)."""
