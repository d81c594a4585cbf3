"""USB scanner discovery against a fake pyusb backend (no hardware): what is listed, and the CLI."""

from __future__ import annotations

import array
import json
from dataclasses import dataclass, field
from types import SimpleNamespace

import libusb_package
import pytest
import usb.backend
import usb.core
from typer.testing import CliRunner

from umat_al.cli import app
from umat_al.errors import ScannerError
from umat_al.scanner import ScannerInfo, detect_device, list_scanners


@dataclass
class FakeDevice:
    vendor_id: int
    product_id: int
    bus: int
    address: int
    interface_classes: list[int]
    strings: dict[int, str] = field(default_factory=dict)  # 1 manufacturer, 2 product, 3 serial
    device_class: int = 0
    readable: bool = True  # False: opening it fails like a device without a udev rule


EPSON = FakeDevice(0x04B8, 0x0151, bus=2, address=7, interface_classes=[0xFF],
                   strings={1: "EPSON", 2: "Perfection V850", 3: "X3KZ001234"})
IMAGING = FakeDevice(0x1234, 0x5678, bus=1, address=4, interface_classes=[0x06],
                     strings={1: "Acme", 2: "FlatScan 9000"})
KEYBOARD = FakeDevice(0x046D, 0xC31C, bus=1, address=2, interface_classes=[0x03, 0x03],
                      strings={1: "Logitech", 2: "USB Keyboard"})
EPSON_HID = FakeDevice(0x04B8, 0x9999, bus=3, address=1, interface_classes=[0x03], strings={1: "EPSON"})
HP_PRINTER = FakeDevice(0x03F0, 0x2B17, bus=3, address=5, interface_classes=[0x07, 0xFF], strings={1: "HP"})
HP_SCANNER = FakeDevice(0x03F0, 0x4605, bus=3, address=6, interface_classes=[0x07, 0x06], strings={1: "HP"})
CANON_LOCKED = FakeDevice(0x04A9, 0x1909, bus=1, address=9, interface_classes=[0xFF],
                          strings={1: "Canon", 2: "CanoScan LiDE 120"}, readable=False)


class FakeBackend(usb.backend.IBackend):
    """Just enough of pyusb's backend interface for enumeration and string descriptors."""

    def __init__(self, devices):
        super().__init__()
        self.devices = list(devices)
        self.opened = 0

    def enumerate_devices(self):
        return iter(self.devices)

    def get_device_descriptor(self, dev):
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=dev.device_class, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=dev.vendor_id, idProduct=dev.product_id,
            bcdDevice=0x0100, iManufacturer=1 if 1 in dev.strings else 0, iProduct=2 if 2 in dev.strings else 0,
            iSerialNumber=3 if 3 in dev.strings else 0, bNumConfigurations=1, address=dev.address, bus=dev.bus,
            port_number=1, port_numbers=(1,), speed=3)

    def get_configuration_descriptor(self, dev, config):
        return SimpleNamespace(bLength=9, bDescriptorType=2, wTotalLength=32,
                               bNumInterfaces=len(dev.interface_classes), bConfigurationValue=1, iConfiguration=0,
                               bmAttributes=0xC0, bMaxPower=1, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        if alt > 0 or intf >= len(dev.interface_classes):
            raise IndexError("no such interface")
        return SimpleNamespace(bLength=9, bDescriptorType=4, bInterfaceNumber=intf, bAlternateSetting=0,
                               bNumEndpoints=0, bInterfaceClass=dev.interface_classes[intf], bInterfaceSubClass=0,
                               bInterfaceProtocol=0, iInterface=0, extra_descriptors=[])

    def open_device(self, dev):
        if not dev.readable:
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=13)
        self.opened += 1
        return dev

    def close_device(self, dev_handle):
        self.opened -= 1

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        desc_type, index = wValue >> 8, wValue & 0xFF
        assert (bmRequestType, bRequest, desc_type) == (0x80, 0x06, 0x03), "only string descriptors are asked"
        if index == 0:
            payload = bytes([4, 3, 0x09, 0x04])  # one LANGID: en-US
        else:
            text = dev_handle.strings[index].encode("utf-16-le")
            payload = bytes([2 + len(text), 3]) + text
        n = min(len(payload), len(data))
        data[:n] = array.array("B", payload[:n])
        return n


def test_lists_scanners_not_keyboards():
    found = list_scanners(backend=FakeBackend([KEYBOARD, EPSON, IMAGING]))
    assert [(s.vendor_id, s.product_id) for s in found] == [(0x1234, 0x5678), (0x04B8, 0x0151)]  # by bus
    assert found[1] == ScannerInfo(0x04B8, 0x0151, "EPSON", "Perfection V850", "X3KZ001234", 2, 7)


def test_identity_names_vendor_product_ids_serial():
    epson = list_scanners(backend=FakeBackend([EPSON]))[0]
    assert epson.identity == "EPSON Perfection V850 [04b8:0151] serial X3KZ001234"
    acme = list_scanners(backend=FakeBackend([IMAGING]))[0]
    assert acme.identity == "Acme FlatScan 9000 [1234:5678]"


def test_vendor_rule_needs_a_scanner_protocol():
    found = list_scanners(backend=FakeBackend([EPSON_HID, HP_PRINTER, HP_SCANNER]))
    assert [(s.vendor_id, s.product_id) for s in found] == [(0x03F0, 0x4605)]


def test_device_class_imaging_counts():
    dev = FakeDevice(0x2222, 0x0001, bus=1, address=1, interface_classes=[0xFF], device_class=0x06)
    assert len(list_scanners(backend=FakeBackend([dev]))) == 1


def test_unreadable_strings_give_none_not_a_crash():
    backend = FakeBackend([CANON_LOCKED])
    (canon,) = list_scanners(backend=backend)
    assert (canon.vendor, canon.product, canon.serial) == ("Canon", None, None)  # vendor from the table
    assert canon.identity == "Canon [04a9:1909]"


def test_handles_are_closed_after_reading_strings():
    backend = FakeBackend([EPSON, IMAGING])
    list_scanners(backend=backend)
    assert backend.opened == 0


def test_detect_device_first_by_bus_and_address():
    assert detect_device(backend=FakeBackend([EPSON, IMAGING])) == "Acme FlatScan 9000 [1234:5678]"
    assert detect_device(backend=FakeBackend([KEYBOARD])) is None


def test_no_backend_is_a_scanner_error(monkeypatch):
    monkeypatch.setattr(libusb_package, "get_libusb1_backend", lambda: None)
    with pytest.raises(ScannerError, match="no USB backend"):
        list_scanners()
    with pytest.raises(ScannerError, match="no USB backend"):
        detect_device()


def test_enumeration_failure_is_a_scanner_error():
    class Broken(FakeBackend):
        def enumerate_devices(self):
            raise usb.core.USBError("LIBUSB_ERROR_IO")

    with pytest.raises(ScannerError, match="LIBUSB_ERROR_IO"):
        list_scanners(backend=Broken([]))


@pytest.fixture
def fake_usb(monkeypatch):
    def use(devices):
        backend = FakeBackend(devices)
        monkeypatch.setattr(libusb_package, "get_libusb1_backend", lambda: backend)
    return use


def test_cli_table(fake_usb):
    fake_usb([KEYBOARD, EPSON])
    result = CliRunner().invoke(app, ["scanner", "list"])
    assert result.exit_code == 0, result.output
    assert "Perfection V850" in result.output and "04b8:0151" in result.output and "X3KZ001234" in result.output
    assert "Keyboard" not in result.output


def test_cli_json(fake_usb):
    fake_usb([EPSON, KEYBOARD, CANON_LOCKED])
    result = CliRunner().invoke(app, ["scanner", "list", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert [r["identity"] for r in rows] == ["Canon [04a9:1909]", "EPSON Perfection V850 [04b8:0151] serial X3KZ001234"]
    assert rows[0]["product"] is None and rows[1]["bus"] == 2


def test_cli_no_scanners_exits_zero(fake_usb):
    fake_usb([KEYBOARD])
    result = CliRunner().invoke(app, ["scanner", "list"])
    assert result.exit_code == 0
    assert "no scanners found" in result.output


def test_cli_no_backend_exits_nonzero(monkeypatch):
    monkeypatch.setattr(libusb_package, "get_libusb1_backend", lambda: None)
    result = CliRunner().invoke(app, ["scanner", "list"])
    assert result.exit_code != 0
    assert "no USB backend (libusb) available" in result.output
    assert "Traceback" not in result.output
