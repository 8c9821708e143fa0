"""Foxglove live: foxglove-sdk's server advertises the recordings' channels, a client that subscribes
receives messages that decode with the advertised schema, and a port it cannot bind is one clear
error. A real WebSocket client (websockets), speaking Foxglove's protocol."""

import asyncio
import base64
import json
import struct

import numpy as np
import pytest
import websockets
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from services.observer.foxglove_live import FoxgloveLive
from shared.errors import ConfigError
from shared.messages import Frame, FrameEncoding
from tests.helpers import vo_input

K = np.array([[200.0, 0.0, 32.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]])
MESSAGE_DATA = 0x01  # the binary opcode of a message on a subscribed channel


def _frame(seq: int) -> Frame:
    image = np.full((64, 64, 3), 40 + seq, np.uint8)
    return Frame.from_image(image, seq=seq, stamp_ns=seq * 100_000_000, K=K, encoding=FrameEncoding.JPEG)


async def _json_op(ws, op: str) -> dict:
    while True:
        message = await asyncio.wait_for(ws.recv(), 5)
        if isinstance(message, str) and json.loads(message)["op"] == op:
            return json.loads(message)


def test_the_channels_are_advertised_and_a_subscription_receives_messages_that_decode():
    live = FoxgloveLive("127.0.0.1", 0)

    async def scenario():
        url = f"ws://127.0.0.1:{live.port}"
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            await _json_op(ws, "serverInfo")
            live.update(_frame(1))
            live.update(vo_input(1))
            channels = {}
            while {"/foxglove/camera", "/foxglove/pose/vo"} - set(channels):
                for channel in (await _json_op(ws, "advertise"))["channels"]:
                    channels[channel["topic"]] = channel
            camera = channels["/foxglove/camera"]
            assert camera["encoding"] == "protobuf" and camera["schemaName"] == "foxglove.CompressedImage"
            subscribe = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": camera["id"]}]}
            await ws.send(json.dumps(subscribe))
            await asyncio.sleep(0.2)  # the subscription reaches the server
            live.update(_frame(2))
            while True:
                message = await asyncio.wait_for(ws.recv(), 5)
                if isinstance(message, bytes) and message[0] == MESSAGE_DATA:
                    break
            subscription, log_time = struct.unpack("<IQ", message[1:13])
            assert subscription == 7 and log_time == 200_000_000
            data = base64.b64decode(camera["schema"])
            schema = Schema(id=1, name=camera["schemaName"], encoding="protobuf", data=data)
            image = DecoderFactory().decoder_for("protobuf", schema)(message[13:])
            assert image.format == "jpeg" and image.data == _frame(2).data

    try:
        asyncio.run(scenario())
    finally:
        live.close()
    assert live.counters.logged >= 3 and live.counters.channels >= 2


def test_a_port_in_use_is_a_configuration_error_naming_it():
    first = FoxgloveLive("127.0.0.1", 0)
    try:
        with pytest.raises(ConfigError, match=f"--foxglove-port {first.port}"):
            FoxgloveLive("127.0.0.1", first.port)
    finally:
        first.close()
