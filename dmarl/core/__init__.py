"""dmarl.core"""
