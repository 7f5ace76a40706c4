"""The PLC interface: the register table (registers), the Modbus TCP/TLS server (server, mbap,
pdu, tls), the RTU slave (rtu) and the PLC-side client (client)."""
