"""Which flatbed scanners are plugged in: USB discovery with pyusb over libusb-package's libusb.

A device counts as a scanner if its device class or one of its interfaces is Imaging (0x06), or it
comes from a vendor that makes scanners (`SCANNER_VENDORS`) and talks a vendor-specific protocol
(class 0xFF on the device or an interface; most Epson, Canon and Plustek flatbeds do).  HP is
not in the list: it makes too many other USB things, so an HP counts only with the Imaging class.
Nothing is sent to a scanner but the standard string-descriptor requests; where the OS refuses
those (no udev rule), names and serial are None and discovery carries on.
"""

from __future__ import annotations

from dataclasses import dataclass

from umat_al.errors import ScannerError

IMAGING_CLASS = 0x06
VENDOR_SPECIFIC_CLASS = 0xFF

#: USB vendor ids of scanner makers, with the name shown when the device's strings are unreadable.
SCANNER_VENDORS = {
    0x04B8: "EPSON",
    0x04A9: "Canon",
    0x07B3: "Plustek",
    0x0638: "Avision",
    0x04C5: "Fujitsu",
    0x05DA: "Microtek",
    0x055F: "Mustek",
    0x04A7: "Visioneer",
    0x040A: "Kodak",
    0x29CC: "Kodak Alaris",
    0x0A82: "Syscan",
}


@dataclass(frozen=True)
class ScannerInfo:
    """One connected scanner.  vendor: the manufacturer string, else the known vendor's name."""

    vendor_id: int
    product_id: int
    vendor: str | None
    product: str | None
    serial: str | None
    bus: int | None
    address: int | None

    @property
    def identity(self) -> str:
        """E.g. 'EPSON Perfection V850 [04b8:0151] serial X' (what a scan's capture device records)."""
        name = " ".join(p for p in (self.vendor, self.product) if p)
        text = f"{name} [{self.vendor_id:04x}:{self.product_id:04x}]".strip()
        return f"{text} serial {self.serial}" if self.serial else text


def default_backend():
    """libusb-1.0 from libusb-package, passed to pyusb explicitly; ScannerError if there is none."""
    try:
        import libusb_package

        backend = libusb_package.get_libusb1_backend()
    except Exception as e:  # a broken install: ImportError, OSError from ctypes
        raise ScannerError(f"no USB backend (libusb) available: {e}") from None
    if backend is None:
        raise ScannerError("no USB backend (libusb) available: libusb-1.0 could not be loaded or initialised "
                           "(reinstall libusb-package, or install libusb-1.0 from your OS packages)")
    return backend


def _classes(dev) -> set[int]:
    """Device class and every interface class (descriptors come from the OS: no I/O to the device)."""
    import usb.core

    found = {int(dev.bDeviceClass)}
    try:
        for cfg in dev:
            found.update(int(intf.bInterfaceClass) for intf in cfg)
    except (usb.core.USBError, NotImplementedError, IndexError):
        pass
    return found


def _is_scanner(dev) -> bool:
    classes = _classes(dev)
    if IMAGING_CLASS in classes:
        return True
    return int(dev.idVendor) in SCANNER_VENDORS and VENDOR_SPECIFIC_CLASS in classes


def _string(dev, attr: str) -> str | None:
    """A string descriptor, or None when the device has none or the OS will not let us read it."""
    import usb.core

    try:
        value = getattr(dev, attr)
    except (usb.core.USBError, ValueError, NotImplementedError, OSError):
        return None
    value = (value or "").strip().strip("\x00").strip()
    return value or None


def _info(dev) -> ScannerInfo:
    import usb.util

    try:
        vendor = _string(dev, "manufacturer") or SCANNER_VENDORS.get(int(dev.idVendor))
        product, serial = _string(dev, "product"), _string(dev, "serial_number")
    finally:
        try:
            usb.util.dispose_resources(dev)
        except Exception:  # closing a handle we may never have opened
            pass
    return ScannerInfo(vendor_id=int(dev.idVendor), product_id=int(dev.idProduct), vendor=vendor,
                       product=product, serial=serial, bus=dev.bus, address=dev.address)


def list_scanners(*, backend=None) -> list[ScannerInfo]:
    """Connected scanners, sorted by (bus, address).  ScannerError if no USB backend or enumeration fails."""
    import usb.core

    backend = backend if backend is not None else default_backend()
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.USBError as e:
        raise ScannerError(f"USB enumeration failed: {e}") from None
    found = [_info(d) for d in devices if _is_scanner(d)]
    return sorted(found, key=lambda s: (s.bus if s.bus is not None else -1,
                                        s.address if s.address is not None else -1))


def detect_device(*, backend=None) -> str | None:
    """Identity of the connected scanner; None if none.  With several, the first by (bus, address).

    Raises ScannerError like `list_scanners` when there is no USB backend.
    """
    found = list_scanners(backend=backend)
    return found[0].identity if found else None
